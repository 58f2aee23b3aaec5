"""agents: controllers, training and evaluation on top of softfinger_env and perception."""
