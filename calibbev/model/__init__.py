"""The CalibBEV network: encoders, multi-camera volumes, BEV alignment (implicit + explicit), losses, presets."""
