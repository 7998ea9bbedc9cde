"""Example gatewayd plugins (docs/plugins.md): a CAN load cell and its wrench estimator."""
