"""Controllers built on the models: open loop, nonlinear MPC (CasADi), linearised MPC (OSQP)."""
