"""Driver plugins, one folder per protocol (installed as ``gatewayd.drivers``); ``base`` is the plugin API."""
