"""The web dashboard: the camera picture with the fleet drawn on it (server.py, static/)."""
