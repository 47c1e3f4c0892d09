"""Impinj R2000 / Indy module: protocol (sans I/O), driver, simulator responder."""
