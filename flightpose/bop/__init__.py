"""The BOP dataset reader: the layout, the PLY meshes and the scenes."""
