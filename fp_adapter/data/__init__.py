"""Demonstrations: the episode file format (one HDF5 file per episode), its writer, reader,
command stream, labels, inspection and plots; safe recording into shared directories, camera
images, layout-seed ranges and the LeRobot export."""
