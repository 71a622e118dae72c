"""``iim_oracle``: the privileged simulation expert as a policy (the upper-bound row of Table 1)."""
