"""Endoscopic data: the synthetic default and the SCARED / Hamlyn / C3VD / video / folder loaders."""
