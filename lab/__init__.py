"""The lab: what needs both sides -- the root command, the demo, the lockstep
simulated sessions and the benchmarks that run commander and executor together."""
