"""Emulated single-cylinder valve head: four electro-hydraulic actuators and a crank encoder."""
