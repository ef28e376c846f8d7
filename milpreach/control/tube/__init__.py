"""The tube-MPC baseline's sets: dlqr, the outer mRPI approximation and the tightened sets at a state."""
