"""Controller gateway: polls joints onto Zenoh, forwards decided overrides to the controller."""
