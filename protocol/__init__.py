"""cellguard wire contract: keys, typed messages, the codec and the controller ASCII protocol."""
