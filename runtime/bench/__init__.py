"""``malc bench``: every benchmark of the runtime's paths, and the learning soak."""
