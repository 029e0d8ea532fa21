"""monitor: which services are alive, their state, counters and loop timing."""
