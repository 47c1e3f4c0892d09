"""EPCglobal LLRP (Low Level Reader Protocol) over TCP: codec, driver, simulated reader (SPEC §13)."""
