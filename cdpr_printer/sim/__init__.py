"""The simulated machine: CiA-402 drives with the servo cascade, fault injection, a separate process."""
