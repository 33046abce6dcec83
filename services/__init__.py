"""Process shells of the services: one module per service, each a thin loop over a core in lps/."""
