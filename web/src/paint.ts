/**
 * Painted garment labels with undo and redo.
 *
 * Labels are one byte per vertex of the quad remesh: 1 = the new garment, 0 = not (skin or a
 * lower layer).  A stroke (pointer down .. up) sets every vertex it touches to one value; undo
 * puts back exactly the values those vertices had before the stroke, redo sets them again.  A new
 * stroke after an undo drops the redo history, as in any editor.
 */

export type Label = 0 | 1;

interface Stroke {
  value: Label;
  indices: Uint32Array;
  before: Uint8Array;
}

export class LabelEditor {
  /** (V,) the current labels; change them only through the editor. */
  readonly labels: Uint8Array;
  /** (V,) the labels the editor started from (the station's version). */
  private base: Uint8Array;
  private undoStack: Stroke[] = [];
  private redoStack: Stroke[] = [];
  private open: { value: Label; touched: Map<number, number> } | null = null;
  /** Most strokes kept for undo (the oldest are forgotten first). */
  readonly maxUndo: number;

  constructor(labels: ArrayLike<number>, maxUndo = 200) {
    for (let i = 0; i < labels.length; i++) {
      const v = labels[i];
      if (v !== 0 && v !== 1) throw new RangeError(`label ${i} is ${v}: labels are 0 (not garment) or 1 (garment)`);
    }
    this.labels = Uint8Array.from(labels);
    this.base = Uint8Array.from(labels);
    this.maxUndo = maxUndo;
  }

  get size(): number {
    return this.labels.length;
  }

  /** Start a stroke that paints `value`. */
  begin(value: Label): void {
    if (this.open) this.end();
    this.open = { value, touched: new Map() };
  }

  /** Paint vertices in the open stroke; returns the indices whose label changed now. */
  paint(indices: Iterable<number>): number[] {
    if (!this.open) throw new Error("paint() outside a stroke: call begin() first");
    const { value, touched } = this.open;
    const changed: number[] = [];
    for (const i of indices) {
      if (!Number.isInteger(i) || i < 0 || i >= this.labels.length) throw new RangeError(`vertex ${i} is outside 0..${this.labels.length - 1}`);
      if (!touched.has(i)) touched.set(i, this.labels[i]);
      if (this.labels[i] !== value) {
        this.labels[i] = value;
        changed.push(i);
      }
    }
    return changed;
  }

  /** Close the stroke; it goes on the undo stack if it changed anything.  Returns whether it did. */
  end(): boolean {
    const s = this.open;
    this.open = null;
    if (!s) return false;
    const idx: number[] = [];
    const before: number[] = [];
    for (const [i, b] of s.touched) {
      if (b !== s.value) {
        idx.push(i);
        before.push(b);
      }
    }
    if (!idx.length) return false;
    this.undoStack.push({ value: s.value, indices: Uint32Array.from(idx), before: Uint8Array.from(before) });
    if (this.undoStack.length > this.maxUndo) this.undoStack.shift();
    this.redoStack = [];
    return true;
  }

  /** Take the open stroke back (a touch that turned out to be a pinch): its vertices get their
   * labels from before it, nothing goes on the undo stack.  Returns the vertices that changed. */
  cancel(): number[] {
    const s = this.open;
    this.open = null;
    if (!s) return [];
    const changed: number[] = [];
    for (const [i, b] of s.touched) {
      if (this.labels[i] !== b) {
        this.labels[i] = b;
        changed.push(i);
      }
    }
    return changed;
  }

  get painting(): boolean {
    return this.open !== null;
  }

  get canUndo(): boolean {
    return this.undoStack.length > 0;
  }

  get canRedo(): boolean {
    return this.redoStack.length > 0;
  }

  /** Undo the last stroke; returns the vertices that changed (empty when there is nothing to undo). */
  undo(): number[] {
    if (this.open) this.end();
    const s = this.undoStack.pop();
    if (!s) return [];
    for (let k = 0; k < s.indices.length; k++) this.labels[s.indices[k]] = s.before[k];
    this.redoStack.push(s);
    return Array.from(s.indices);
  }

  /** Redo the last undone stroke; returns the vertices that changed. */
  redo(): number[] {
    if (this.open) this.end();
    const s = this.redoStack.pop();
    if (!s) return [];
    for (let k = 0; k < s.indices.length; k++) this.labels[s.indices[k]] = s.value;
    this.undoStack.push(s);
    return Array.from(s.indices);
  }

  /** Vertices whose label differs from the station's version. */
  changedFromBase(): number {
    let n = 0;
    for (let i = 0; i < this.labels.length; i++) if (this.labels[i] !== this.base[i]) n++;
    return n;
  }

  get dirty(): boolean {
    return this.changedFromBase() > 0;
  }

  /** Start again from new labels (a new version from the station); the history is cleared. */
  reset(labels: ArrayLike<number>): void {
    if (labels.length !== this.labels.length) throw new RangeError(`expected ${this.labels.length} labels, got ${labels.length}`);
    this.labels.set(labels);
    this.base = Uint8Array.from(labels);
    this.undoStack = [];
    this.redoStack = [];
    this.open = null;
  }

  /** The number of garment (1) labels. */
  countGarment(): number {
    let n = 0;
    for (let i = 0; i < this.labels.length; i++) n += this.labels[i];
    return n;
  }
}

/**
 * The brush radius (metres) for a pointer: a pen's pressure (0..1) scales it from a quarter of
 * the set size to the full size; a mouse (which reports 0.5 while pressed, or 0) paints at the set size.
 */
export function brushRadius(size: number, pointerType: string, pressure: number): number {
  if (pointerType !== "pen") return size;
  const p = Math.min(1, Math.max(0, Number.isFinite(pressure) ? pressure : 0.5));
  return size * (0.25 + 0.75 * p);
}
