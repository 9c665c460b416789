"""Reading and writing: NIfTI label maps and label schemes, sample sheets, PLY meshes."""
