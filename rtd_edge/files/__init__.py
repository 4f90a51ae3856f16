"""Files in and out: regular-file inputs, atomic outputs that never replace an input."""
