"""Stored tracks: the chunk codec, reads of the archive (tracks, positions at an instant), exports and
retention."""
