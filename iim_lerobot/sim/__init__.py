"""The simulated plastic-bag world (MuJoCo 4 flex shells with elasto-plasticity)."""
