"""plcsafe: safety monitoring with programmable light curtains."""
