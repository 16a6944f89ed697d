"""Capture-side processing of phone scans: readers of capture formats, face landmarks and masks."""
