"""PyLabRobot on a rainbot bench: two transfers written in PyLabRobot's own API.

Run it against the simulated bench (no hardware):

    rainbot-svc up --sim &                    # the bench, its services, the twin and the console
    python examples/plr_transfers.py /tmp/rainbot-sim/bench.toml

or against a real bench's config. The e-stop (console, `rainbot-svc estop`) stops it mid-protocol: the
operation in progress raises rainbot's EStopped, which the script may catch.
"""

import asyncio
import sys

from pylabrobot.liquid_handling import LiquidHandler

from rainbot.plr import RainbotBackend

config = sys.argv[1] if len(sys.argv) > 1 else "bench.toml"

# The bench's own deck, as PyLabRobot resources named as in the deck file: "tips", "plate", and each
# tube by its own name ("red", "water"); the trackers start as the bench's tracked deck is now.
lh = LiquidHandler(backend=RainbotBackend(config), deck=RainbotBackend.deck_for(config))


async def main() -> None:
    await lh.setup()  # homes the gantry, and starts a run (its log, run-ctl, the dead-man lease)
    try:
        tips = lh.deck.get_resource("tips")
        plate = lh.deck.get_resource("plate")
        for source, well, ul in (("red", "A1", 300), ("water", "A1", 500)):
            fresh = next(spot for spot in tips.get_all_items() if spot.tracker.has_tip)
            await lh.pick_up_tips([fresh])
            await lh.aspirate([lh.deck.get_resource(source)], vols=[ul])
            await lh.dispense(plate[well], vols=[ul])
            await lh.discard_tips()
        print(f"plate:A1 holds {plate.get_item('A1').tracker.get_used_volume():.0f} uL")
    finally:
        await lh.stop()  # ends the run and closes the bus session, an error or not


asyncio.run(main())
