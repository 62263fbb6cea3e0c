"""The measured-data loop: read measurements, fit the plant, diagnose, report."""
