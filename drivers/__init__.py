"""Device interfaces (``drivers.base``), the URL registry and the real drivers."""
