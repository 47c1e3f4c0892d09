"""The pose core (thesis ch. 9-10, SPEC §2-§6): pure computation, no I/O."""
