"""Camera calibration with a ChArUco board, from the printed board to a SPEC §6 file.

- `board`: the board definition (`BoardSpec`), detection in an image, printable SVG / PNG;
- `intrinsics`: camera matrix and distortion from several views (OpenCV's calibrateCamera);
- `surface`: the environment frame from one view of the board lying on the shelf -> a pinhole file;
- `fov`: the thesis' tape-measure file, checked as a view that can exist;
- `overlay`: the check image (surface grid, axes, antenna zones drawn through the calibration);
- `schema`: the intrinsics-only file of `rfid-pose calibrate intrinsics`;
- `synthetic`: the board rendered through known cameras, for tests and the benchmark.
"""
