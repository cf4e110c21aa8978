"""Scripted runs behind the command line."""
