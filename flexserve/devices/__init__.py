"""Device clients: the ATI Axia80 over NetFT RDT (UDP) and the UR controller over RTDE (TCP)."""
