"""rfid-pose: the pose of RFID-tagged boxes from a reader, their PML and one camera frame."""

__version__ = "0.1.0"
