"""How good a reconstruction is: `scan` measures a model against its ground-truth scan
(Table 1's depth errors, face-region distances), `experiment` deforms the generic head
onto points sampled from a known surface, `figures` draws the pictures that come with
the numbers."""
