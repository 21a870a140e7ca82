"""Deployment: the certified filter where control engineers run it.

CasADi Functions of the learned networks and of the switch decision, generated C code whose header
names the certificate, the safety constraint inside an MPC, and a gymnasium environment and wrapper.
"""
