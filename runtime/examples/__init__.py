"""Numbered, runnable examples of malc's API (each ``python -m runtime.examples.NN_name``);
``tests/runtime/test_examples.py`` runs every one of them."""
