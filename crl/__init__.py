"""crl: closed-loop training of instruction-guided, token-compressed VLA policies."""
