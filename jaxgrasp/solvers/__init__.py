"""Solvers: NSGA-II and adaptive DE behind one contract, the selection kernel, the polish, the certificate, robust plans."""
