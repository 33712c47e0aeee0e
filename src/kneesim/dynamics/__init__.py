"""Stanmore knee-simulator dynamics under ISO 14243-1-style loading."""
