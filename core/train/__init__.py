"""Training the shared decoders and the codebook dictionaries (paper Sec. 3.2-3.3, Supp. B)."""
