from rtd_edge.cli import console_main

console_main()
