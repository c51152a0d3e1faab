"""The optimiser's mathematics: the recipe space, the forward model of a mix's spectrum, the Gaussian process and
the objectives, bands and bias the closed loop uses. No bus, no bench: a campaign (lab/plans/campaign) asks it."""
