"""Input/output: case files, calibration, DICOM/RTSTRUCT/NIfTI, PLY, atomic writes."""
