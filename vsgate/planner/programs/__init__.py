"""Robot programs as one path and one planning problem: pieces, blends, exact stops, the sinking of one stretch between exact stops at a time."""
