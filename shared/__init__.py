"""bunny-teleop common library: messages, codec, bus, service lifecycle, robot models."""
