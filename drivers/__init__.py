"""Hardware behind small interfaces: RFID readers and cameras, each with a simulator."""
