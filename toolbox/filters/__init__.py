"""Safety filters: the filter protocol, switch, QP (exact / OSQP / cvxpy) and deployment."""
