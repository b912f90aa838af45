"""Deployment: the numpy bundle a robot loads (export) and policy replay on recorded sessions."""
