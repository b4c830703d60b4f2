"""The Zenoh side of vsgate: gateway service, client, configuration, test router."""
