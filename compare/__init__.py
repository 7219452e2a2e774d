"""Experiments: ``wam4d compare`` runs arms x seeds through every stage and reports them."""
