"""Intermec Basic Reader Interface (BRI): protocol (sans I/O), driver, simulator responder."""
