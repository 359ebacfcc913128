"""Training: the flow-matching action policy, the preference losses and the round-based trainer."""
