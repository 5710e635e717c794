"""Request and response models, one module per resource (``RigCreate``, ``RigPublic``, ``JobCreate``...)."""
