"""The digital twin of the Fig.2 bench (paper.md section 3, MODEL-NOTES.md)."""
