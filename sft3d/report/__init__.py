"""What the terminal shows: status, inspect, eval and run summaries (rich tables)."""
