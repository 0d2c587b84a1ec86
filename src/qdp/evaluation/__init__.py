"""Roll-outs, metrics, videos and result tables."""
