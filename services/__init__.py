"""cellguard services: one package per process, plus the shared code in services.common."""
