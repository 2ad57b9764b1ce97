//! The 26 two-person action classes of NTU RGB+D 120 used by the paper, with their sentences.
//! Class ids are indices into [`CLASSES`], ordered by NTU action number.

pub struct ClassInfo {
    /// NTU RGB+D action number (A050 ... A120).
    pub ntu_action: u32,
    pub name: &'static str,
    pub symmetric: bool,
    /// The actor's sentence (active voice); for symmetric classes the sentence of both.
    pub active: &'static str,
    /// The receiver's sentence (passive voice); equals `active` for symmetric classes.
    pub passive: &'static str,
}

const fn asym(ntu_action: u32, name: &'static str, active: &'static str, passive: &'static str) -> ClassInfo {
    ClassInfo { ntu_action, name, symmetric: false, active, passive }
}

const fn sym(ntu_action: u32, name: &'static str, both: &'static str) -> ClassInfo {
    ClassInfo { ntu_action, name, symmetric: true, active: both, passive: both }
}

pub const NUM_CLASSES: usize = 26;

pub const CLASSES: [ClassInfo; NUM_CLASSES] = [
    asym(50, "punch/slap", "a person punches the other person", "a person is punched by the other person"),
    asym(51, "kick", "a person kicks the other person", "a person is kicked by the other person"),
    asym(52, "push", "a person pushes the other person", "a person is pushed by the other person"),
    asym(53, "pat on back", "a person pats the other person on the back", "a person is patted on the back by the other person"),
    asym(54, "point finger", "a person points a finger at the other person", "a person is pointed at by the other person"),
    sym(55, "hugging", "two people hug each other"),
    asym(56, "give something", "a person gives something to the other person", "a person is given something by the other person"),
    asym(57, "touch pocket", "a person touches the other person's pocket", "a person has their pocket touched by the other person"),
    sym(58, "shaking hands", "two people shake hands"),
    sym(59, "walking towards each other", "two people walk towards each other"),
    sym(60, "walking apart", "two people walk apart from each other"),
    asym(106, "hit with something", "a person hits the other person with something", "a person is hit with something by the other person"),
    asym(107, "wield knife", "a person wields a knife towards the other person", "a person is threatened with a knife by the other person"),
    asym(108, "knock over", "a person knocks the other person over", "a person is knocked over by the other person"),
    asym(109, "grab stuff", "a person grabs something from the other person", "a person has something grabbed by the other person"),
    asym(110, "shoot with gun", "a person shoots at the other person with a gun", "a person is shot at with a gun by the other person"),
    asym(111, "step on foot", "a person steps on the other person's foot", "a person has their foot stepped on by the other person"),
    sym(112, "high-five", "two people give each other a high-five"),
    sym(113, "cheers and drink", "two people raise their glasses and drink"),
    sym(114, "carry something together", "two people carry something together"),
    asym(115, "take a photo", "a person takes a photo of the other person", "a person is photographed by the other person"),
    asym(116, "follow", "a person follows the other person", "a person is followed by the other person"),
    asym(117, "whisper", "a person whispers in the other person's ear", "a person is whispered to by the other person"),
    sym(118, "exchange things", "two people exchange things with each other"),
    asym(119, "support somebody", "a person supports the other person", "a person is supported by the other person"),
    sym(120, "rock-paper-scissors", "two people play rock-paper-scissors"),
];

/// Whether a flag's `name` names the class `class_name`: the whole name or one of its
/// '/'-separated parts ("punch" or "slap" for "punch/slap").
pub fn names_class(name: &str, class_name: &str) -> bool {
    class_name == name || class_name.split('/').any(|part| part == name)
}

/// Class id of an NTU action number, if it is one of the 26.
pub fn class_of_ntu_action(action: u32) -> Option<usize> {
    CLASSES.iter().position(|c| c.ntu_action == action)
}
