"""The simulated lab: C-arm kinematics, optical and X-ray renderers, DICOM writer, truth files."""
