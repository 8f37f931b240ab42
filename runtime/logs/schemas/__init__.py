"""JSON Schemas (``jsonschema`` encoding) of the MCAP channels in DESIGN.md's Logs section.

``malc.*.json`` are generated from malc's record types (``runtime.logs.records``,
``runtime.trial.TrialSummary``): change the type, then run ``python -m runtime.logs.records``;
do not edit them by hand (a test compares each file with its generated text). ``foxglove.*``
are Foxglove's own files, verbatim (``runtime.logs.channels.FOXGLOVE_SCHEMAS``).
"""
