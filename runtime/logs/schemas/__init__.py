"""JSON Schemas (``jsonschema`` encoding) of the MCAP channels in DESIGN.md's Logs section."""
