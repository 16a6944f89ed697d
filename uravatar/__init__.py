"""URAvatar: universal relightable Gaussian codec avatars, as a staged pipeline."""

__version__ = "0.1.0"
