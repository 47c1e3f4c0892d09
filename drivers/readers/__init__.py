"""RFID reader drivers: sans-I/O protocol parsers, serial/TCP transports, simulators."""
