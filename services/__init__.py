"""clarkeflow services: one module per service, each runnable on its own (``clarkeflow <service>``)."""
