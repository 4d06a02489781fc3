"""Procedural towns with a satellite orthophoto and drives through them."""
