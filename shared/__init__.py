"""The common kit every rainbot service uses: keys, messages, bus, service base, deck, config, lab client."""
