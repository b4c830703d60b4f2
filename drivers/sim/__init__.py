"""Simulated CiA 402 drives and arm on a python-can bus."""
