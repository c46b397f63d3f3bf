"""The service: composes sqpd.models and the sqpd.client schema over FastAPI and Zenoh."""
