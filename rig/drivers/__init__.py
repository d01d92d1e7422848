"""Real drivers: each speaks its device's own protocol."""
