"""One network-server message stored and fused in one transaction: the ingest pipeline, the replay of
late and re-sent uplinks, reprocessing, GNSS fixes on demand, and which facility (and origin) a badge
belongs to."""
