"""Decision rules shared by the expert and the learned policies."""
