"""Personalized avatars: loading, driving, rendering, export."""
