"""`cushion launch`: a deployment manifest (hosts, routers, links, placement) and the per-host launcher."""
