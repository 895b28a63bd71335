"""What both UIs draw: robot mesh assets and link poses."""
