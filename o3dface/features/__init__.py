"""The calibration's input points (Section 3.1 of the paper): `points` refines the S1
clicks and builds the S2 tracks, `tracking` follows corners from view to view,
`view_order` puts the views in the order of the head's turn."""
