"""Session analysis on angle series: summaries, gait cycles, repetitions."""
