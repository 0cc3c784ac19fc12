"""Live streams for `pneudiag watch`: sources, frame decoders, the session, the dashboard."""
