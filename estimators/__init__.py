"""State estimation for the TSE: the Kalman filter fusing mocap markers with the encoder-predicted pose."""
