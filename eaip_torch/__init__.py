"""eaip_torch."""
