"""cmaskill_sim: a PyBullet re-creation of FurnitureBench's one_leg assembly (cameras, touch, expert)."""
