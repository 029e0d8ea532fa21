"""haptics-driver: robot fingertip touch (FSR frames) -> vibration PWM over serial to the glove."""
