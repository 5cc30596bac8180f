"""Sylvan mission: the onboard navigator, the vehicle client, the sightings link, the station, and their
composition into simulated flights and mission scripts."""
