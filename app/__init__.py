"""FARM Lab application: backend API, lab runtime, live view, command line."""
