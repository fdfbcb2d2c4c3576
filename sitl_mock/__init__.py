"""sitl_mock: a MAVLink vehicle whose closed-loop heading follows a discrete transfer function
P(z). Run it with ``sitl-mock``; see docs/sitl-mock.md. Never imports gcs_ilc."""
