"""Rendering: lat-long environment maps, lighting, Gaussian splatting, radiance transfer."""
