"""What `rtd-edge bench` runs: the configurations it times and the table it prints."""
