"""sitl_mock: a MAVLink vehicle whose closed-loop heading follows a discrete transfer function P(z)."""
