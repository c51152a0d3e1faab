"""The common kit several rainbot services use: keys, messages, the bus, the service base, config, deck, clock,
identity, roles, the latch and the dead-man. The lab client (frontends, the procedure engine) is `lab/`."""
