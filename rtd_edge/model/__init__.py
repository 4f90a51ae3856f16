"""The model file, torch-free: its contract, digest, protobuf reading, kinds and names, shared weights."""
