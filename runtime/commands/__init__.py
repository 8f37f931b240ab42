"""One module per ``malc`` command; each has ``main(args) -> exit code``."""
