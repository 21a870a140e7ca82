"""CasADi building blocks and the one CasADi → torch lowering."""
