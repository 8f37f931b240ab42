"""The configuration tools, re-exported from the driver contract (``drivers.settings``).

Drivers and the runtime build their sections with the same ``spec``, ``parse_section`` and
``to_toml``; they live in ``drivers.settings`` because a driver may import nothing of the
runtime.
"""

from drivers.settings import MAX_INT, describe, parse_section, spec, to_toml, toml_value

__all__ = ["MAX_INT", "describe", "parse_section", "spec", "to_toml", "toml_value"]
