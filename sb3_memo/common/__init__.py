"""Reusable parts shared by the algorithms: trial history buffers, trial wrappers and callbacks."""
