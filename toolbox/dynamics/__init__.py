"""Symbolic dynamics: discrete systems declared in CasADi (bicycle, particle) and the joint system F."""
