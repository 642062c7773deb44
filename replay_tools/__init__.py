"""Readers (C3D, TRC), the recording format, recorder, replayer and synthetic subjects."""
