"""The launcher (`lps up`) and `lps service`."""
