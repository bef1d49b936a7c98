"""`moca3d predict`: one picture or many, the shared set-up and what is written."""
