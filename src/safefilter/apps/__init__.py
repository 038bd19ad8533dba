"""Worked applications from the paper. Apps import the library, never the reverse."""
