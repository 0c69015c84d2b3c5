"""`python -m o3dface`: the same as the `o3dface` command."""
from .cli import main

raise SystemExit(main())
