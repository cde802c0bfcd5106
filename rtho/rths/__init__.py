"""Real-time hybrid simulation core: rigs, simulated plants, compensation, stability, the loop."""
