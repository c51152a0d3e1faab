"""A CEID campaign: the closed loop of the optimiser's proposals, each prepared and measured on the bench
(`campaign.py` on one bench, `fleet.py` over several), with an operator's approval gate (`approval.py`)."""
