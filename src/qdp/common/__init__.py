"""The lowest room: small helpers every other room may import (no MuJoCo, no torch, no qdp imports)."""
