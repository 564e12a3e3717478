"""The FusionKit mesh services, one package each: ``python -m fusionkit_services.<name>``."""
