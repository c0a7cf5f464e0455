"""Lab deployment helpers: the lab certificate authority and node certificates (:mod:`twin.lab.certs`)."""
