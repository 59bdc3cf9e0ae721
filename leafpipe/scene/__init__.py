"""Shot facts that the simulation, the render and the USD cache share: species and the leaf atlas,
the camera, the sun, and the set pieces. Plain data and numpy; imports only the base modules."""
