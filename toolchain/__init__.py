"""iol-gen: input/output linearization by time delay control (TDC) and time delay observer (TDO)."""
