"""Evacuations: who is safe at a muster point, who may still be in danger, who is unaccounted for.

``muster`` classifies each badge (pure), ``store`` starts, reads, records and ends an evacuation
in the database, ``watch`` streams the board's changes to the live stream and keeps the record.
"""
