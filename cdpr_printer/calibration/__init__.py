"""The paper's calibration (§3.3): fits of frame, pulleys, winding, preload and platform pose."""
