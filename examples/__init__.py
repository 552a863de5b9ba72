"""Examples of the plug-in API and the pytest plugin (not part of the installed package)."""
