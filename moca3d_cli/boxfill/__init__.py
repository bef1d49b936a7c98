"""SAM2 box completion: the network and the tight boxes it gives for annotations without one."""
