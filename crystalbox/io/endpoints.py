"""The bus's defaults that the command line shows without loading Zenoh."""

#: Where the embedded router listens and where clients connect unless told otherwise.
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"

#: The environment variable naming the bus security settings file (TLS, user/password, access control).
BUS_CONFIG_ENV = "CRYSTALBOX_BUS_CONFIG"
