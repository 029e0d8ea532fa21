"""router: a Zenoh router in a bunny service (the zenoh wheel ships no zenohd)."""
