"""Contact models: pose in, six contact loads out (elastic foundation, Kriging surrogate)."""

from kneesim.contact.base import ContactModel

__all__ = ["ContactModel"]
