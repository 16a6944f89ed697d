"""The capture bundle's format tag (``capture.json``), written by the synthetic world and the
Goliath importers and checked by 00_ingest: one definition, so a version bump reaches every
writer and the reader together."""

CAPTURE_FORMAT = "uravatar-capture"
CAPTURE_VERSION = 1
