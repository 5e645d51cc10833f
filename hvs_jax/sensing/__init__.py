"""Sensor models: Kinect v2 (EtoH) and EinH stereo from ray-cast geometry, fusion, the Master."""
