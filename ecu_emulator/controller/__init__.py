"""What the paper's FPGA does: it sees only sampled current, coil voltage,
supply voltage, gas pressure and coil temperature, never the true lift."""
