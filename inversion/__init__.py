"""Inversion of (eta_a, eta_f, mu_g) against measured avalanche velocity profiles."""
