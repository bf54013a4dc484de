// Colours of the two sides (leader, follower) and of further series.
import { COLORS, paletteColor } from "./plots.js";

/** "leader" / "follower" / a palette index -> a CSS colour. */
export function sideColor(side) {
  if (side === "leader") return COLORS.leader();
  if (side === "follower") return COLORS.follower();
  return paletteColor(typeof side === "number" ? side : 2);
}
