"""The arm: its dynamics models (analytic and URDF) and its description for display."""
