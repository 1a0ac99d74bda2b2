"""The geongrasp command line, benchmark runners and speed benchmarks."""
