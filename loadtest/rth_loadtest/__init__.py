"""MuJoCo-driven load test for rth."""
