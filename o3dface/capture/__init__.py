"""The conditions of a real capture, applied to exact synthetic views.

`conditions` names them (each off by default) and the `photo` preset; `lighting` shades
the head under lights fixed in the room; `background` draws the static room behind it;
`sensor` is the camera's side (exposure, white balance, blur, noise, JPEG); `person`
the subject's side (expressions, an imperfect turn). The geometry stays exact: the
cameras written with a dataset still project its ground truth onto the images.
"""
