"""One module per job type; each is a thin call into fite_core."""
