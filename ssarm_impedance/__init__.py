"""ssarm_impedance: position-based impedance (admittance) control of the wiping task."""
