"""The vendored three.js ES modules linked into one script the page can carry inline.

A page opened from file:// cannot import modules from sibling files (NOTES.md), so the
modules become functions in one inline `<script type="module">`: each module's body runs
inside an arrow function that first takes its imports from the modules before it and
returns its exports as an object. The vendored files are rollup builds and one addon, whose
module syntax is a run of `import {…} from "…"` / `export {…} from "…"` statements at the
top and one `export {…}` at the end; anything else is refused, so a new three.js version
that breaks this fails the page build, not the page.
"""
from __future__ import annotations

import re
from importlib import resources

from ..errors import OutputError

VENDOR = "vendor/three"
# (file, the specifiers other modules import it by, the script's variable for its exports)
MODULES = (("three.core.min.js", ("./three.core.min.js",), "__three_core"),
           ("three.module.min.js", ("three",), "THREE"),
           ("OrbitControls.js", ("three/addons/controls/OrbitControls.js",), "__orbit_controls"))

_COMMENTS = re.compile(r"\s*(?:/\*.*?\*/\s*|//[^\n]*\n\s*)*", re.S)
_FROM = re.compile(r"(import|export)\s*\{([^}]*)\}\s*from\s*([\"'])(.+?)\3\s*;?")
_EXPORT = re.compile(r"export\s*\{([^}]*)\}\s*;?\s*$")
_MODULE_SYNTAX = re.compile(r"(?:^|[;{}\s])(?:import|export)\s*[{*]")


def three_script() -> str:
    """three.js and its OrbitControls as one script: `THREE` holds three's exports and
    `__orbit_controls.OrbitControls` the controls; the licence comes first."""
    folder = resources.files(__package__).joinpath(VENDOR)
    licence = folder.joinpath("LICENSE").read_text(encoding="utf-8")
    version = folder.joinpath("VERSION").read_text(encoding="utf-8").splitlines()[0]
    names = {spec: variable for _, specs, variable in MODULES for spec in specs}
    parts = [f"/* {version}\n{licence.replace('*/', '* /')}*/"]
    for file, _, variable in MODULES:
        parts.append(f"const {variable} = {link_module(folder.joinpath(file).read_text(encoding='utf-8'), names, file)};")
    script = "\n".join(parts)
    if "</script" in script.lower():
        raise OutputError(f"{VENDOR}: the library holds '</script', which would end the inline script")
    return script


def link_module(source: str, names: dict[str, str], file: str) -> str:
    """One ES module's `source` as an arrow function call that returns its exports;
    `names` maps each import specifier to the variable holding that module's exports."""
    position, lines, exported = 0, [], []
    while True:
        position = _COMMENTS.match(source, position).end()
        statement = _FROM.match(source, position)
        if statement is None:
            break
        kind, bindings, _, specifier = statement.groups()
        if specifier not in names:
            raise OutputError(f"{VENDOR}/{file}: imports {specifier!r}, which is not vendored")
        pairs = _bindings(bindings)
        if kind == "import":
            lines.append("const {" + ", ".join(f"{a}: {b}" for a, b in pairs) + f"}} = {names[specifier]};")
        else:
            exported += [f"{b}: {names[specifier]}.{a}" for a, b in pairs]
        position = statement.end()
    tail = _EXPORT.search(source, position)
    if tail is None:
        raise OutputError(f"{VENDOR}/{file}: no trailing export {{…}} statement")
    body = source[position:tail.start()]
    if _MODULE_SYNTAX.search(body):
        raise OutputError(f"{VENDOR}/{file}: module syntax inside the body, which this linker does not handle")
    exported += [f"{b}: {a}" for a, b in _bindings(tail.group(1))]
    return "(() => {\n" + "\n".join(lines) + "\n" + body + "\nreturn {" + ", ".join(exported) + "};\n})()"


def _bindings(text: str) -> list[tuple[str, str]]:
    """'a as b, c' -> [('a', 'b'), ('c', 'c')]: (name in the module, name outside)."""
    pairs = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, alias = item.partition(" as ")
        pairs.append((name.strip(), (alias or name).strip()))
    return pairs
