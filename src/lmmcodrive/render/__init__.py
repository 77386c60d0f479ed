"""Pictures: the map preview, BEV rasters and animations. Nothing in the domain layers imports this package."""
