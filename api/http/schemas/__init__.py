"""Request and response models, one module per resource, one model per use."""
