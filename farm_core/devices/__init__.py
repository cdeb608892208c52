"""Device interfaces, their sample types, and the real drivers (simulated twins live in ``sim``)."""
