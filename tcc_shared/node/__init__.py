"""Node shells: opening a python-can bus, the realtime and lockstep schedulers, shared CLI options."""
